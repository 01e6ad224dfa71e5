"""``dtcbf reproduce robustness``: the filter on its model while the plant differs. The runs
are simulate's with a plant that is not the filter's system; the table's numbers are those of
the saved trajectories; the exact plant is the paper's V-D run; not part of ``reproduce all``."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd

from dtcbf import Trajectory, cli, simulate
from dtcbf.experiments import EXTRA, REGISTRY, hocbf
from dtcbf.experiments.arm import ArmSetup
from dtcbf.experiments.robustness import euler_unicycle, rk4_unicycle

BOTH_ENGINES = False  # the experiment's filters choose their engine as a user's would


def test_robustness_writes_runs_table_figures_and_summary(tmp_path, capsys):
    code = cli.main([
        "reproduce", "robustness", "--out", str(tmp_path), "--set", "arm_steps=400",
        "--set", "mass_errors=[-0.2, 0.0, 0.2]", "--set", "unicycle_dts=[0.1]",
        "--set", "unicycle_time=4.0",
    ])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    folder = tmp_path / "robustness"
    for name in ("robustness_arm_masses.png", "robustness_unicycle_rk4.png"):
        assert (folder / name).stat().st_size > 0
    table = pd.read_parquet(folder / "robustness.parquet")
    doc = json.loads((folder / "summary.json").read_text())
    names = ["arm-mass-20%", "arm-mass+0%", "arm-mass+20%", "unicycle-euler-dt0.1",
             "unicycle-rk4-dt0.1"]  # fmt: skip
    assert [r["name"] for r in doc["runs"]] == names and list(table["run"]) == names
    for name in names:
        tr = Trajectory.load(folder / f"{name}.npz")
        row = table[table["run"] == name].iloc[0]
        mins = [float(v.min()) for v in tr.barriers.values()]
        assert row["max_violation"] == max(0.0, -min(mins))
        assert row["infeasible_steps"] == int((~tr.feasible).sum())
        if name != "unicycle-euler-dt0.1":  # a plant object other than the filter's model
            assert tr.meta["model_mismatch"] is True
            assert row["max_model_error"] == float(tr.values["model_error"].max())
    # the exact plant: the model's own dynamics, the paper's V-D run
    exact = Trajectory.load(folder / "arm-mass+0%.npz")
    assert float(exact.values["model_error"].max()) == 0.0
    cfg = hocbf.Config(arm=ArmSetup(**{**ArmSetup().__dict__, "steps": 400}))
    spec = hocbf.run_specs(cfg)[0]
    paper = simulate(spec.system, spec.filter, spec.x0, steps=400, nominal=spec.nominal)
    np.testing.assert_allclose(exact.x, paper.x, rtol=0, atol=1e-12)
    assert doc["claims"][0]["held"] is True


def test_the_rk4_plant_is_a_fourth_order_integrator():
    """One RK4 step of the unicycle at a constant turn rate and no acceleration against the
    exact arc; the Euler model's error is first order."""
    x0 = np.array([0.0, 0.0, 0.3, 1.2])
    u = np.array([0.8, 0.0])

    def exact(t):
        th = x0[2] + u[0] * t
        R = x0[3] / u[0]
        return np.array([R * (np.sin(th) - np.sin(x0[2])), -R * (np.cos(th) - np.cos(x0[2])), th,
                         x0[3]])  # fmt: skip

    errs = {}
    for dt in (0.1, 0.05):
        errs[dt] = (
            np.linalg.norm(rk4_unicycle(dt).step(x0, u, 0) - exact(dt)),
            np.linalg.norm(euler_unicycle(dt).step(x0, u, 0) - exact(dt)),
        )
    assert errs[0.1][0] / errs[0.05][0] > 25  # local error O(dt^5): ratio 32
    assert 3 < errs[0.1][1] / errs[0.05][1] < 5  # local error O(dt^2): ratio 4


def test_robustness_is_not_part_of_reproduce_all():
    assert "robustness" in EXTRA and "robustness" not in REGISTRY


def test_a_bad_robustness_setting_is_one_line_exit_2(tmp_path, capsys):
    assert cli.main(["reproduce", "robustness", "--out", str(tmp_path),
                     "--set", "mass_errors=[-2.0]"]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert "mass_errors [-2.0]" in err and len(err.strip().splitlines()) == 1
