"""The feasibility maps: one table of sweep rows, a figure per map, a summary whose runs are
the maps (their totals read from the table), and not part of ``reproduce all``."""

from __future__ import annotations

import json

import pandas as pd

from dtcbf import cli
from dtcbf.experiments import EXTRA, REGISTRY

BOTH_ENGINES = False  # the sweeps' workers choose their engine


def test_maps_write_table_figures_and_summary(tmp_path, capsys):
    code = cli.main([
        "reproduce", "maps", "--out", str(tmp_path), "--set", "steps=150",
        "--set", "vd_gamma1=[0.3, 0.9]", "--set", "vd_gamma2=[0.1, 0.5]",
        "--set", "ve_u1_min=[-400, -200]", "--set", "ve_gamma2=[0.05, 0.2]",
        "--set", "workers=1",
    ])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    folder = tmp_path / "maps"
    assert (folder / "map_vd_h1_gammas.png").stat().st_size > 0
    assert (folder / "map_ve_fixed_vs_adaptive.png").stat().st_size > 0
    table = pd.read_parquet(folder / "maps.parquet")
    doc = json.loads((folder / "summary.json").read_text())
    assert doc["experiment"] == "maps" and doc["partial"] is False
    assert [r["name"] for r in doc["runs"]] == ["vd_h1_gammas", "ve_fixed", "ve_adaptive"]
    for run in doc["runs"]:
        rows = table[table["map"] == run["name"]]
        assert len(rows) == run["points"] == 4
        assert run["infeasible_steps"] == int(rows["infeasible_steps"].sum())
        assert run["steps"] == 4 * 150
    adaptive = table[table["map"] == "ve_adaptive"]
    assert set(adaptive["run"]) == {"adaptive-400", "adaptive-200"}
    assert set(table[table["map"] == "ve_fixed"]["run"]) == {"fixed-400", "fixed-200"}
    assert doc["claims"][0]["evidence"].startswith("adaptive fewer infeasible steps at ")


def test_maps_are_not_part_of_reproduce_all(capsys):
    assert "maps" in EXTRA and "maps" not in REGISTRY
    assert cli.main(["list"]) == 0
    assert "maps" in capsys.readouterr().out


def test_a_bad_map_axis_is_one_line_exit_2(tmp_path, capsys):
    assert cli.main(["reproduce", "maps", "--out", str(tmp_path), "--set", "vd_gamma1=[]"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "vd_gamma1 = []" in err[0]
