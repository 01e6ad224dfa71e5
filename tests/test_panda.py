"""``dtcbf reproduce panda``: the Franka Panda from its URDF (Pinocchio) through its joint
limits, torque limits and a table plane; skipped only when the [robots] extra is absent."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from dtcbf import DTCBFError, Trajectory, cli
from dtcbf.experiments import EXTRA, REGISTRY

BOTH_ENGINES = False  # Pinocchio models run on the host engine

pytest.importorskip("pinocchio")


def test_panda_writes_runs_figures_and_summary(tmp_path, capsys):
    assert cli.main(["reproduce", "panda", "--out", str(tmp_path), "--set", "steps=250"]) == 0, (
        capsys.readouterr().err
    )
    folder = tmp_path / "panda"
    for name in ("panda_joint_angles.png", "panda_tool_height.png", "panda_torques.png"):
        assert (folder / name).stat().st_size > 0
    doc = json.loads((folder / "summary.json").read_text())
    assert [r["name"] for r in doc["runs"]] == ["panda", "unfiltered"]
    run = doc["runs"][0]
    assert run["steps"] == 250 and run["infeasible_steps"] == 0 and run["max_violation"] == 0.0
    tr = Trajectory.load(folder / "panda.npz")
    free = Trajectory.load(folder / "unfiltered.npz")
    assert len(tr.barriers) == 15  # 14 joint limits and the table
    assert min(float(v.min()) for v in tr.barriers.values()) >= 0.0
    assert min(float(v.min()) for v in free.barriers.values()) < -0.05  # the nominal crosses
    assert np.abs(tr.u - tr.u_nom).max() > 1.0  # the filter acted
    held = {c["id"]: c["held"] for c in doc["claims"]}
    assert held[1] is True and held[2] is True


def test_a_missing_urdf_names_the_extra(monkeypatch):
    from dtcbf.experiments import panda

    monkeypatch.setattr(sys, "path", [])
    with pytest.raises(DTCBFError, match=r"pip install 'dtcbf\[robots\]'"):
        panda.panda_urdf()


def test_panda_is_not_part_of_reproduce_all():
    assert "panda" in EXTRA and "panda" not in REGISTRY


# -- the UR5 and its moving ball ----------------------------------------------------------------


def test_ur5_keeps_the_tool_out_of_the_moving_ball(tmp_path, capsys):
    """``dtcbf reproduce ur5``: the ball meets the nominal tool point at t = 3 s; the
    unfiltered law goes through it, the filter keeps out with every step feasible."""
    assert cli.main(["reproduce", "ur5", "--out", str(tmp_path), "--set", "steps=360"]) == 0, (
        capsys.readouterr().err
    )
    folder = tmp_path / "ur5"
    for name in ("ur5_ball_distance.png", "ur5_joint_angles.png", "ur5_torques.png"):
        assert (folder / name).stat().st_size > 0
    doc = json.loads((folder / "summary.json").read_text())
    run = doc["runs"][0]
    assert run["steps"] == 360 and run["infeasible_steps"] == 0 and run["max_violation"] == 0.0
    tr = Trajectory.load(folder / "ur5.npz")
    free = Trajectory.load(folder / "unfiltered.npz")
    assert len(tr.barriers) == 13  # 12 joint limits and the ball
    assert float(tr.barriers["ball"].min()) >= -1e-9
    assert float(free.barriers["ball"].min()) < -0.05  # the nominal law enters the ball
    held = {c["id"]: c["held"] for c in doc["claims"]}
    assert held[1] is True and held[2] is True
    assert "ur5" in EXTRA and "ur5" not in REGISTRY


def test_a_moving_ball_is_read_where_it_will_be(rng):
    """The keep-out of a moving centre is time-varying: h(x, k) uses the centre at k, its
    batch (repeated configurations computed once) equals the one-state calls at their own
    times, and its gradient is the frame Jacobian's (central differences)."""
    from dtcbf.experiments import ur5

    _, _, _, ball, _, centre = ur5.build(ur5.Config())
    assert ball.time_varying and ball.has_gradient
    x = np.concatenate([rng.uniform(-2, 2, 6), rng.normal(size=6)])
    X = np.repeat(x[None, :], 4, axis=0)
    K = np.array([0, 0, 300, 301])
    got = ball.batch(X, K)
    want = [ball(x, int(k)) for k in K]
    assert np.array_equal(got, want) and got[0] == got[1] and got[2] != got[3]
    p = ball.position(x[:6])
    assert abs(got[2] - (np.linalg.norm(p - centre(300)) - ur5.Config().radius)) < 1e-12
    E = 1e-6
    for k in (0, 300):
        g = ball.gradient(x, k)
        fd = np.array([(ball(x + E * e, k) - ball(x - E * e, k)) / (2 * E) for e in np.eye(12)])
        np.testing.assert_allclose(g, fd, rtol=0, atol=1e-8)
