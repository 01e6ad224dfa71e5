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
