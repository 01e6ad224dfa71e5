"""Manipulators from Pinocchio (dtcbf.models.pinocchio_model) and Cartesian barriers
(dtcbf.cartesian).

The 3-link stand-in arm of SPEC Sec. 1 is built here as a pinocchio.Model from its geometry
(joints, link placements, rod inertias), not from its closed forms, and compared with
ElbowArm3; the Panda (example-robot-data's URDF) is checked against the Lagrangian itself
(finite differences of Pinocchio's kinetic and potential energies). Frame positions are
compared with the arm's forward kinematics written out here.

Every test needing Pinocchio asks for the ``pin`` fixture (pytest.importorskip): only those
skip when it is absent.
"""

from __future__ import annotations

import math
import os
import pickle
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

import dtcbf
from dtcbf.errors import DTCBFError, RelativeDegreeError, ShapeError, ValidationError
from dtcbf.models import (
    ElbowArm3,
    JointLimits,
    PinocchioModel,
    discrete_manipulator,
    joint_limits_of,
    pinocchio_model,
)

BOTH_ENGINES = False  # Pinocchio models run on the host; the engine tests pick theirs

T = 0.01
FINGERS = ["panda_finger_joint1", "panda_finger_joint2"]
ARMS = {
    "default": dict(masses=(30.0, 30.0, 30.0), lengths=(1.0, 1.0, 1.0), gravity=9.81),
    "asymmetric": dict(masses=(3.0, 5.0, 7.0), lengths=(1.1, 0.7, 1.3), gravity=9.0),
}
# the stand-in's torque bounds (SPEC Sec. 2) and the paper's PD gains
U_MIN = np.array([-1000.0, -1600.0, -800.0])
U_MAX = np.array([800.0, 1400.0, 1000.0])
KP = np.diag([5000.0, 6000.0, 4000.0])
KD = np.diag([300.0, 500.0, 100.0])


@pytest.fixture(scope="module")
def pin():
    return pytest.importorskip("pinocchio")


def elbow_model(pin, masses, lengths, gravity):
    """The stand-in arm as a pinocchio.Model, from its geometry (SPEC Sec. 1).

    Joint 1 yaws about z at the base; the shoulder (joint 2) sits at height l1 on the column;
    joints 2 and 3 turn about their local x axis, and links 2 and 3 point along their local y
    axis, so that a positive q2 raises link 2 (Rx(q2) turns y towards z): q2 is the elevation
    of link 2, q3 the angle of link 3 relative to link 2. Link 1 has only the yaw inertia
    I1z = m1 (l1/4)^2 / 2 (its centre on the axis); links 2 and 3 are thin rods: centre at
    l/2, m l^2/12 about the two axes perpendicular to the rod, none about its own axis.
    A frame "tip" marks the end of link 3, "elbow" the start of link 3.
    """
    m1, m2, m3 = masses
    l1, l2, l3 = lengths
    model = pin.Model()
    model.name = "elbow3"
    model.gravity = pin.Motion(np.array([0.0, 0.0, -gravity]), np.zeros(3))

    def rod(m, l):
        return pin.Inertia(
            m, np.array([0.0, l / 2, 0.0]), np.diag([m * l * l / 12, 0.0, m * l * l / 12])
        )

    def at(p):
        return pin.SE3(np.eye(3), np.array(p, dtype=float))

    column = pin.Inertia(
        m1, np.array([0.0, 0.0, l1 / 2]), np.diag([0.0, 0.0, m1 * (l1 / 4) ** 2 / 2])
    )
    frame = 0
    parent = 0
    for name, joint, placement, body in (
        ("yaw", pin.JointModelRZ(), at([0, 0, 0]), column),
        ("shoulder", pin.JointModelRX(), at([0, 0, l1]), rod(m2, l2)),
        ("elbow", pin.JointModelRX(), at([0, l2, 0]), rod(m3, l3)),
    ):
        parent = model.addJoint(parent, joint, placement, name)
        frame = model.addJointFrame(parent, frame)
        model.appendBodyToJoint(parent, body, pin.SE3.Identity())
    kind = pin.FrameType.OP_FRAME
    model.addFrame(pin.Frame("elbow_point", parent, frame, at([0, 0, 0]), kind))
    model.addFrame(pin.Frame("tip", parent, frame, at([0, l3, 0]), kind))
    return model


def tip_position(q, lengths):
    """The stand-in's tip by hand: the reach r = l2 c2 + l3 c23 along the yawed y axis."""
    l1, l2, l3 = lengths
    q1, q2, q3 = q
    r = l2 * math.cos(q2) + l3 * math.cos(q2 + q3)
    return np.array(
        [-math.sin(q1) * r, math.cos(q1) * r, l1 + l2 * math.sin(q2) + l3 * math.sin(q2 + q3)]
    )


@pytest.fixture(scope="module")
def elbow(pin):
    return pinocchio_model(elbow_model(pin, **ARMS["default"]))


def panda_urdf() -> Path:
    """example-robot-data's Panda, found through the installed distribution's file list (the
    wheel has no Python loader)."""
    import importlib.metadata

    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError:
        pytest.skip("example-robot-data is not installed (pip install 'dtcbf[robots]')")
    for f in dist.files or ():
        if str(f).endswith("panda_description/urdf/panda.urdf"):
            return Path(str(dist.locate_file(f)))
    pytest.fail("example-robot-data is installed but has no panda_description/urdf/panda.urdf")


@pytest.fixture(scope="module")
def panda(pin):
    return pinocchio_model(panda_urdf(), lock=FINGERS)


def random_states(rng, count, n, scale=math.pi):
    return rng.uniform(-scale, scale, size=(count, n)), rng.normal(scale=2.0, size=(count, n))


# -- without Pinocchio ------------------------------------------------------------------------


def test_import_without_pinocchio_and_the_fix_named():
    """``import dtcbf``, ``dtcbf.models`` and ``dtcbf.cartesian`` work with Pinocchio blocked;
    calling the functions raises DTCBFError with the install command."""
    code = (
        "import sys\n"
        "sys.modules['pinocchio'] = None\n"  # import pinocchio raises ImportError
        "import dtcbf, dtcbf.models, dtcbf.cartesian\n"
        "from dtcbf.errors import DTCBFError\n"
        "for call in (lambda: dtcbf.models.pinocchio_model('x.urdf'),\n"
        "             lambda: dtcbf.models.joint_limits_of(object()),\n"
        "             lambda: dtcbf.cartesian.frame_above(object(), 'tip', 0.0)):\n"
        "    try:\n"
        "        call()\n"
        "    except DTCBFError as exc:\n"
        "        assert \"pip install 'dtcbf[robots]'\" in str(exc), exc\n"
        "    else:\n"
        "        raise SystemExit('no error')\n"
        "assert 'pinocchio' not in [m for m in sys.modules if sys.modules[m] is not None]\n"
        "print('ok')\n"
    )
    env = dict(os.environ, DTCBF_ENGINE="host")
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


def test_missing_pinocchio_raises_dtcbf_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "pinocchio", None)  # import pinocchio raises ImportError
    with pytest.raises(DTCBFError, match=r"not installed.*pip install 'dtcbf\[robots\]'"):
        pinocchio_model("robot.urdf")


# -- the stand-in arm -------------------------------------------------------------------------


@pytest.mark.parametrize("params", list(ARMS))
def test_stand_in_matches_elbow_arm(pin, rng, params):
    """B = crba and f = C^T qd - g of the arm built from its geometry equal ElbowArm3's closed
    forms (themselves checked against the Lagrangian in test_manipulator.py)."""
    model = pinocchio_model(elbow_model(pin, **ARMS[params]))
    arm = ElbowArm3(**ARMS[params])
    assert isinstance(model, PinocchioModel) and model.n == 3
    for q, qd in zip(*random_states(rng, 50, 3)):
        B = model.inertia(q)
        # 1e-10 relative to the entries' size (B is O(10-100) kg m^2, f O(1e3) N m)
        assert_allclose(B, arm.inertia(q), rtol=0, atol=1e-10 * max(1.0, np.abs(B).max()))
        f = model.generalized_force(q, qd)
        assert_allclose(
            f, arm.generalized_force(q, qd), rtol=0, atol=1e-10 * max(1.0, np.abs(f).max())
        )
        assert np.array_equal(B, B.T)


@pytest.mark.parametrize("policy", ["unit", "reference-ratio", "callable"])
def test_stand_in_discrete_step_matches(pin, elbow, rng, policy):
    """discrete_manipulator on the Pinocchio model takes ElbowArm3's step, whatever a_k."""

    def rd(t):
        return np.array([math.cos(t), 0.65 * math.cos(0.65 * t), -1.5 * math.sin(1.5 * t)])

    kw = {"a": policy}
    if policy == "reference-ratio":
        kw["reference_velocity"] = rd
    if policy == "callable":
        kw["a"] = lambda k: np.array([1.0, 0.5 + 0.01 * k, 2.0])
    sys_pin = discrete_manipulator(elbow, T=T, **kw)
    sys_ref = discrete_manipulator(ElbowArm3().model(), T=T, **kw)
    Q, QD = random_states(rng, 8, 3)
    X = np.hstack([Q, QD])
    U = rng.uniform(U_MIN, U_MAX, size=(8, 3))
    for k, (x, u) in enumerate(zip(X, U)):
        assert_allclose(sys_pin.step(x, u, k), sys_ref.step(x, u, k), rtol=1e-10, atol=1e-10)
        f0, G = sys_pin.affine_terms(x, k)
        f0r, Gr = sys_ref.affine_terms(x, k)
        assert_allclose(f0, f0r, rtol=1e-10, atol=1e-10)
        assert_allclose(G, Gr, rtol=1e-10, atol=1e-14)
    assert_allclose(
        sys_pin.step_batch(X, U, 3), sys_ref.step_batch(X, U, 3), rtol=1e-10, atol=1e-10
    )


# -- the Panda --------------------------------------------------------------------------------


def test_panda_from_urdf_with_fingers_locked(pin, panda):
    assert panda.n == 7
    assert panda.joint_names == tuple(f"panda_joint{i}" for i in range(1, 8))
    assert [name for name, _ in panda.locked] == FINGERS
    lim = panda.limits
    assert isinstance(lim, JointLimits) and joint_limits_of(panda) is lim
    # the URDF's <limit> tags (panda.urdf of example-robot-data 6)
    assert_allclose(lim.q_max[[0, 1, 3]], [2.8973, 1.7628, -0.0698])
    assert_allclose(lim.q_min[[0, 5]], [-2.8973, -0.0175])
    assert_allclose(lim.qd_max, [2.175] * 4 + [2.61] * 3)
    assert_allclose(lim.qd_min, -lim.qd_max)
    assert_allclose(lim.u_max, [87.0] * 4 + [12.0] * 3)
    assert_allclose(lim.u_min, -lim.u_max)
    assert not lim.q_max.flags.writeable
    # the same limits read from the pinocchio.Model
    again = joint_limits_of(panda.pin_model)
    for field in ("q_min", "q_max", "qd_min", "qd_max", "u_min", "u_max"):
        assert np.array_equal(getattr(again, field), getattr(lim, field))


def _panda_states(rng, panda, count):
    lo, hi = panda.limits.q_min, panda.limits.q_max
    return rng.uniform(lo, hi, size=(count, 7)), rng.normal(scale=1.0, size=(count, 7))


def test_panda_inertia_symmetric_positive_definite(pin, panda, rng):
    data = panda.pin_model.createData()
    for q, qd in zip(*_panda_states(rng, panda, 20)):
        B = panda.inertia(q)
        assert np.array_equal(B, B.T)
        assert np.linalg.eigvalsh(B).min() > 0
        # the kinetic energy Pinocchio computes by its own recursion (not crba)
        ke = pin.computeKineticEnergy(panda.pin_model, data, q, qd)
        assert_allclose(0.5 * qd @ B @ qd, ke, rtol=1e-12)


def test_panda_force_is_dL_dq(pin, panda, rng):
    """f against central differences of L = KE(q, qd) - P(q), both from Pinocchio's energy
    functions. Step 1e-6 rad: truncation ~1e-12 L''', rounding ~1e-16 |L| / 1e-6 ~ 1e-9."""
    model = panda.pin_model
    data = model.createData()

    def lagrangian(q, qd):
        return pin.computeKineticEnergy(model, data, q, qd) - pin.computePotentialEnergy(
            model, data, q
        )

    step = 1e-6
    for q, qd in zip(*_panda_states(rng, panda, 10)):
        f = panda.generalized_force(q, qd)
        fd = np.array(
            [
                (lagrangian(q + step * e, qd) - lagrangian(q - step * e, qd)) / (2 * step)
                for e in np.eye(7)
            ]
        )
        assert_allclose(f, fd, rtol=1e-6, atol=1e-6 * max(1.0, np.abs(fd).max()))


def test_panda_locked_fingers_equal_the_full_model(pin, panda, rng):
    """Locking the fingers at 0 restricts the full model to q_fingers = 0: B is the full
    model's upper-left block there, and f its first 7 entries at zero finger velocity."""
    full = pinocchio_model(panda_urdf())
    assert full.n == 9
    for q, qd in zip(*_panda_states(rng, panda, 5)):
        qf, qdf = np.concatenate([q, [0.0, 0.0]]), np.concatenate([qd, [0.0, 0.0]])
        assert_allclose(panda.inertia(q), full.inertia(qf)[:7, :7], rtol=1e-12, atol=1e-14)
        assert_allclose(
            panda.generalized_force(q, qd),
            full.generalized_force(qf, qdf)[:7],
            rtol=1e-12,
            atol=1e-10,
        )
    # locked at another position: recorded, and the hand's inertia moves with the fingers
    opened = pinocchio_model(panda_urdf(), lock={FINGERS[0]: 0.04, FINGERS[1]: 0.04})
    assert opened.locked == ((FINGERS[0], (0.04,)), (FINGERS[1], (0.04,)))
    q = np.zeros(7)
    qf = np.concatenate([q, [0.04, 0.04]])
    assert_allclose(opened.inertia(q), full.inertia(qf)[:7, :7], rtol=1e-12, atol=1e-14)


def test_models_pickle(pin, panda, elbow):
    """A model sent to another process computes the same (Pinocchio's Data is made there)."""
    q, qd = np.linspace(-1, 1, 7), np.linspace(0.5, -0.5, 7)
    again = pickle.loads(pickle.dumps(panda))
    assert np.array_equal(again.inertia(q), panda.inertia(q))
    assert np.array_equal(again.generalized_force(q, qd), panda.generalized_force(q, qd))
    dtcbf.check_picklable(discrete_manipulator(elbow, T=T), "system")


# -- bad input --------------------------------------------------------------------------------


def _chain(pin, joints, *, frames=True):
    """A chain of joints, each with a 1 kg body (and its joint frame unless frames=False)."""
    model = pin.Model()
    model.name = "chain"
    parent, frame = 0, 0
    for name, joint in joints:
        parent = model.addJoint(parent, joint, pin.SE3(np.eye(3), np.array([0.0, 0.3, 0.1])), name)
        if frames:
            frame = model.addJointFrame(parent, frame)
        body = pin.Inertia(1.0, np.array([0.0, 0.1, 0.0]), np.diag([0.02, 0.01, 0.02]))
        model.appendBodyToJoint(parent, body, pin.SE3.Identity())
    return model


def test_unsupported_joints_are_refused_with_the_fix(pin):
    model = _chain(pin, [("base", pin.JointModelRZ()), ("spinner", pin.JointModelRUBZ())])
    with pytest.raises(
        ValidationError, match=r"joint 'spinner' is a JointModelRUBZ \(nq = 2, nv = 1\).*revolute"
    ):
        pinocchio_model(model)
    with pytest.raises(ValidationError, match="spinner"):
        joint_limits_of(model)
    assert pinocchio_model(model, lock=["spinner"]).n == 1  # locked, it is no longer a joint
    # pinocchio.buildReducedModel needs the joint frames (without them it can crash Python)
    bare = _chain(
        pin, [("base", pin.JointModelRZ()), ("spinner", pin.JointModelRUBZ())], frames=False
    )
    with pytest.raises(ValidationError, match="no joint frame for the joint.*addJointFrame"):
        pinocchio_model(bare, lock=["spinner"])
    flyer = _chain(pin, [("root", pin.JointModelFreeFlyer()), ("arm", pin.JointModelRY())])
    with pytest.raises(ValidationError, match="'root' is a JointModelFreeFlyer.*fixed-base"):
        pinocchio_model(flyer)


def test_bad_arguments(pin, tmp_path):
    model = elbow_model(pin, **ARMS["default"])
    with pytest.raises(ValidationError, match="no joint 'shouldr'.*did you mean 'shoulder'"):
        pinocchio_model(model, lock=["shouldr"])
    with pytest.raises(ValidationError, match="lock = 'elbow'.*lock=\\['elbow'\\]"):
        pinocchio_model(model, lock="elbow")
    with pytest.raises(dtcbf.ArgumentError, match="did you mean 'lock'"):
        pinocchio_model(model, locks=["elbow"])
    with pytest.raises(ValidationError, match="twice"):
        pinocchio_model(model, lock=["elbow", "elbow"])
    with pytest.raises(ValidationError, match="every joint"):
        pinocchio_model(model, lock=["yaw", "shoulder", "elbow"])
    with pytest.raises(ShapeError, match=r"lock\['elbow'\] has shape \(2,\)"):
        pinocchio_model(model, lock={"elbow": [0.1, 0.2]})
    with pytest.raises(ValidationError, match="is not a file"):
        pinocchio_model(tmp_path / "missing.urdf")
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name=")
    with pytest.raises(ValidationError, match="could not read it as a URDF"):
        pinocchio_model(bad)
    with pytest.raises(ValidationError, match=r"model_or_urdf = 3 \(int\)"):
        pinocchio_model(3)
    with pytest.raises(ValidationError, match="joint_limits_of: model"):
        joint_limits_of([1, 2])
    arm = pinocchio_model(model)
    with pytest.raises(ShapeError, match=r"q has shape \(2,\), expected \(3,\)"):
        arm.inertia(np.zeros(2))


def test_absent_limits_are_infinite(pin):
    model = _chain(pin, [("free", pin.JointModelRZ())])  # no limits given
    inf = np.inf
    j1 = 1
    j2 = model.addJoint(
        j1, pin.JointModelPX(), pin.SE3.Identity(), "slide",
        np.array([-3.0]), np.array([4.0]), np.array([-2.0]), np.array([2.0]),
        np.array([-0.5]), np.array([0.7]), np.zeros(1), np.zeros(1), np.zeros(1),
    )  # fmt: skip
    model.appendBodyToJoint(j2, pin.Inertia(1.0, np.zeros(3), np.eye(3)), pin.SE3.Identity())
    lim = joint_limits_of(model)
    assert lim.names == ("free", "slide")
    assert_allclose(lim.q_min, [-inf, -0.5])
    assert_allclose(lim.q_max, [inf, 0.7])
    assert_allclose(lim.qd_max, [inf, 2.0])
    assert_allclose(lim.qd_min, [-inf, -2.0])
    assert_allclose(lim.u_min, [-inf, -3.0])
    assert_allclose(lim.u_max, [inf, 4.0])


# -- engines ----------------------------------------------------------------------------------


def _table_filter(elbow, engine, height=0.8):
    from dtcbf.cartesian import frame_above

    system = discrete_manipulator(elbow, T=T)
    cbf = dtcbf.HighOrderCBF(frame_above(elbow, "tip", height, name="table"), gammas=(0.3, 0.3))
    return dtcbf.SafetyFilter(system, [cbf], u_min=U_MIN, u_max=U_MAX, engine=engine)


X0 = np.array([0.0, 0.3, -0.3, 0.0, 0.0, 0.0])


def test_auto_engine_falls_back_to_host_with_one_warning(pin, elbow):
    flt = _table_filter(elbow, "auto")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for _ in range(2):
            assert flt.solve(X0, np.zeros(3)).feasible
    found = [w for w in caught if issubclass(w.category, dtcbf.EngineWarning)]
    assert len(found) == 1
    assert "Pinocchio models run on the host engine" in str(found[0].message)
    assert flt.engine == "host"


def test_host_engine_has_no_warning(pin, elbow):
    flt = _table_filter(elbow, "host")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert flt.solve(X0, np.zeros(3)).feasible
    assert flt.engine == "host"
    with pytest.raises(
        ValidationError, match="engine='compiled'.*Pinocchio models run on the host"
    ):
        _table_filter(elbow, "compiled").solve(X0, np.zeros(3))


def test_frame_barrier_on_a_compiled_system_names_itself(pin, elbow):
    """The ElbowArm3 step compiles; a Pinocchio frame barrier does not, and says why."""
    from dtcbf.cartesian import frame_above

    system = discrete_manipulator(ElbowArm3().model(), T=T)
    cbf = dtcbf.HighOrderCBF(frame_above(elbow, "tip", 0.8, name="table"), gammas=(0.3, 0.3))
    flt = dtcbf.SafetyFilter(system, [cbf], u_min=U_MIN, u_max=U_MAX, engine="auto")
    with pytest.warns(
        dtcbf.EngineWarning, match="barrier 'table'.*Pinocchio frame barriers run on the host"
    ):
        assert flt.solve(X0, np.zeros(3)).feasible


# -- Cartesian barriers -----------------------------------------------------------------------


def test_frame_barriers_equal_independent_kinematics(pin, elbow, rng):
    from dtcbf.cartesian import (
        FrameBarrier,
        frame_above,
        frame_box,
        frame_half_space,
        frame_sphere_keepout,
    )

    lengths = ARMS["default"]["lengths"]
    normal = np.array([0.3, -0.4, 1.2])
    centre = np.array([0.2, 0.5, 1.4])
    above = frame_above(elbow, "tip", 0.8)
    plane = frame_half_space(elbow.pin_model, "tip", normal, 0.7)  # a pinocchio.Model works too
    sphere = frame_sphere_keepout(elbow, "tip", centre, 0.25)
    faces = frame_box(elbow, "tip", [-1.5, -np.inf, 0.1], [1.5, 1.8, np.inf])
    assert isinstance(above, FrameBarrier) and above.frame == "tip"
    assert above.name == "tip_above" and plane.name == "tip_plane" and sphere.name == "tip_keepout"
    assert [b.name for b in faces] == ["tip_x_min", "tip_x_max", "tip_y_max", "tip_z_min"]
    Q, QD = random_states(rng, 30, 3)
    X = np.hstack([Q, QD])
    P = np.array([tip_position(q, lengths) for q in Q])
    assert_allclose(np.array([above.position(q) for q in Q]), P, atol=1e-12)
    assert_allclose(above.batch(X), P[:, 2] - 0.8, atol=1e-12)
    assert_allclose([above(x) for x in X], P[:, 2] - 0.8, atol=1e-12)
    assert_allclose(plane.batch(X), 0.7 - P @ normal, atol=1e-12)
    assert_allclose(sphere.batch(X), np.linalg.norm(P - centre, axis=1) - 0.25, atol=1e-12)
    expected = np.stack([P[:, 0] + 1.5, 1.5 - P[:, 0], 1.8 - P[:, 1], P[:, 2] - 0.1], axis=1)
    assert_allclose(np.stack([b.batch(X) for b in faces], axis=1), expected, atol=1e-12)
    # another frame, chosen by index: the elbow point
    fid = elbow.pin_model.getFrameId("elbow_point")
    mid = frame_above(elbow, fid, 0.0)
    q = Q[0]
    assert_allclose(mid(X[0]), 1.0 + math.sin(q[1]), atol=1e-12)
    again = pickle.loads(pickle.dumps(sphere))
    assert again.batch(X[:3]).tolist() == sphere.batch(X[:3]).tolist()


def test_frame_barrier_bad_input(pin, elbow):
    from dtcbf.cartesian import frame_above, frame_box, frame_half_space, frame_sphere_keepout

    with pytest.raises(ValidationError, match="no such frame; did you mean 'tip'"):
        frame_above(elbow, "tipp", 0.8)
    with pytest.raises(ValidationError, match="frame = 99: the model 'elbow3' has frames 0 to"):
        frame_above(elbow, 99, 0.8)
    with pytest.raises(ValidationError, match=r"frame = 1\.5 \(float\)"):
        frame_above(elbow, 1.5, 0.8)
    with pytest.raises(ValidationError, match="height = nan"):
        frame_above(elbow, "tip", float("nan"))
    with pytest.raises(ValidationError, match="normal is \\(0, 0, 0\\)"):
        frame_half_space(elbow, "tip", [0, 0, 0], 1.0)
    with pytest.raises(ShapeError, match=r"normal has shape \(2,\), expected \(3,\)"):
        frame_half_space(elbow, "tip", [0, 1], 1.0)
    with pytest.raises(ValidationError, match=r"lower\[2\] = 2.0 exceeds upper\[2\] = 1.0"):
        frame_box(elbow, "tip", [0, 0, 2], [1, 1, 1])
    with pytest.raises(ValidationError, match="radius = -1"):
        frame_sphere_keepout(elbow, "tip", [0, 0, 0], -1)
    with pytest.raises(ValidationError, match="give a PinocchioModel"):
        frame_above(ElbowArm3().model(), "tip", 0.8)
    h = frame_above(elbow, "tip", 0.8, name="table")
    with pytest.raises(ShapeError, match=r"x has shape \(3,\), expected \(6,\)"):
        h(np.zeros(3))
    other = discrete_manipulator(pinocchio_model(elbow.pin_model, lock=["elbow"]), T=T)
    with pytest.raises(ValidationError, match="barrier 'table' is on the frame 'tip'.*nx = 4"):
        dtcbf.SafetyFilter(other, [dtcbf.HighOrderCBF(h, gammas=(0.3, 0.3))], engine="host")


def test_frame_barriers_have_relative_degree_two(pin, elbow):
    from dtcbf.cartesian import frame_above, frame_sphere_keepout

    system = discrete_manipulator(elbow, T=T)
    x = np.array([0.2, 0.3, -0.4, 0.1, -0.2, 0.3])
    scale = 0.5 * (U_MAX - U_MIN)
    for h in (frame_above(elbow, "tip", 0.8), frame_sphere_keepout(elbow, "tip", [0, 1, 0], 0.2)):
        assert dtcbf.detect_relative_degree(system, h, x, input_scale=scale) == 2
        flt = dtcbf.SafetyFilter(
            system,
            [dtcbf.HighOrderCBF(h, gammas=(0.3, 0.3))],
            u_min=U_MIN,
            u_max=U_MAX,
            engine="host",
        )
        flt.check_relative_degree(x)  # passes
        wrong = dtcbf.SafetyFilter(
            system, [dtcbf.HighOrderCBF(h, gammas=(0.3,))], u_min=U_MIN, u_max=U_MAX, engine="host"
        )
        with pytest.raises(RelativeDegreeError, match="has relative degree 2") as info:
            wrong.check_relative_degree(x)
        assert info.value.detected == 2 and info.value.declared == 1


def test_closed_loop_keeps_the_tip_above_the_table(pin, elbow):
    """The PD law (with gravity compensation) drives the tip 1.4 m below the table top; the
    filter keeps h = p_z - 0.8 >= 0 at every step, every step feasible, the rows nonlinear in
    u (Cartesian position of q_{k+2}) decided by the SQP; recorded h equals the hand-written
    forward kinematics of the recorded states."""
    goal = np.array([0.5, -0.4, -0.6])  # tip height 1 + sin(-0.4) + sin(-1.0) = -0.23 m
    lengths = ARMS["default"]["lengths"]

    def nominal(k, x):
        q, qd = x[:3], x[3:]
        return KP @ (goal - q) - KD @ qd - elbow.generalized_force(q, np.zeros(3))

    flt = _table_filter(elbow, "host")
    system = flt.system
    steps = 120
    free = dtcbf.simulate(
        system, None, X0, steps=steps, nominal=nominal, barriers=[flt.blocks[0].barrier]
    )
    assert free.barriers["table"].min() < -1.0  # the nominal law alone crosses the table
    run = dtcbf.simulate(system, flt, X0, steps=steps, nominal=nominal)
    assert not run.partial and run.feasible.all()
    h = run.barriers["table"]
    assert h.min() >= 0.0, f"h < 0 at step {int(np.argmin(h))}: {h.min()!r}"
    assert h[-1] < 1e-3  # it did press against the table: the constraint was active
    assert np.abs(run.u - run.u_nom).max() > 100.0
    assert (run.u >= U_MIN - 1e-9).all() and (run.u <= U_MAX + 1e-9).all()
    heights = np.array([tip_position(x[:3], lengths)[2] for x in run.x])
    assert_allclose(h, heights - 0.8, atol=1e-12)


def test_panda_closed_loop_keeps_the_hand_above_the_table(pin, panda):
    """The Panda's tool point over a table top at 0.35 m: a computed-torque law towards a
    configuration 0.18 m below it, the torque limits of the URDF."""
    from dtcbf.cartesian import frame_above

    h = frame_above(panda, "panda_hand_tcp", 0.35, name="table")
    q_goal = np.array([0.0, 0.9, 0.0, -1.2, 0.0, 2.4, 0.8])
    q0 = np.array([0.0, -0.3, 0.0, -2.0, 0.0, 1.8, 0.8])
    assert h.position(q0)[2] > 0.45 and h.position(q_goal)[2] < 0.2

    def nominal(k, x):  # B(q) (25 e - 10 qd) - f(q, qd): stable for the wrist's small inertia
        q, qd = x[:7], x[7:]
        return panda.inertia(q) @ (25.0 * (q_goal - q) - 10.0 * qd) - panda.generalized_force(q, qd)

    system = discrete_manipulator(panda, T=T)
    flt = dtcbf.SafetyFilter(
        system,
        [dtcbf.HighOrderCBF(h, gammas=(0.3, 0.3))],
        u_min=panda.limits.u_min,
        u_max=panda.limits.u_max,
        engine="host",
    )
    x0 = np.concatenate([q0, np.zeros(7)])
    steps = 80
    free = dtcbf.simulate(system, None, x0, steps=steps, nominal=nominal, barriers=[h])
    assert free.barriers["table"].min() < -0.05
    run = dtcbf.simulate(system, flt, x0, steps=steps, nominal=nominal)
    assert run.feasible.all()
    assert run.barriers["table"].min() >= 0.0
    assert np.abs(run.u - run.u_nom).max() > 0.1  # the filter acted
    data = panda.pin_model.createData()  # the tool point's height by Pinocchio's full FK
    fid = panda.pin_model.getFrameId("panda_hand_tcp")
    heights = []
    for x in run.x:
        pin.framesForwardKinematics(panda.pin_model, data, x[:7])
        heights.append(data.oMf[fid].translation[2])
    assert_allclose(run.barriers["table"], np.array(heights) - 0.35, atol=1e-12)
