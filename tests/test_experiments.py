"""The reproduced experiments: outputs, summary schema, determinism, consistency."""

from __future__ import annotations

import json

import numpy as np
import pytest

import dtcbf
from dtcbf.errors import ConfigError
from dtcbf.experiments import REGISTRY, get
from dtcbf.experiments.common import apply_overrides, parse_assignments

RUN_KEYS = {
    "name", "adaptive", "steps", "partial", "u_min", "u_max", "infeasible_steps",
    "first_infeasible_step", "max_violation", "max_input_violation", "min_barrier",
    "solve_time_us",
}  # fmt: skip


def _short(name: str, steps: int):
    mod = get(name)
    over = {"steps": steps} if name == "example1" else {"arm": {"steps": steps}}
    if name == "adaptive":
        over["u1_mins"] = [-400.0]
    return mod, apply_overrides(mod.Config(), over)


def _check_summary(out, name: str, summary: dict) -> None:
    on_disk = json.loads((out / name / "summary.json").read_text())
    assert on_disk == summary, "summary.json on disk must equal the returned summary"
    assert summary["experiment"] == name
    assert summary["dtcbf_version"] == dtcbf.__version__
    assert summary["partial"] is False
    assert summary["claims"], "every experiment states its claims"
    for c in summary["claims"]:
        assert set(c) == {"id", "text", "held", "evidence"}
        assert isinstance(c["held"], bool) and c["evidence"]
    for r in summary["runs"]:
        assert RUN_KEYS <= set(r), f"run {r['name']} misses {RUN_KEYS - set(r)}"
        tr = dtcbf.Trajectory.load(out / name / f"{r['name']}.npz")
        # the summary is computed from the trajectory that was saved
        assert r["steps"] == tr.steps
        assert r["infeasible_steps"] == int((~tr.feasible).sum())
        first = r["first_infeasible_step"]
        assert first == (int(tr.infeasible_steps[0]) if tr.infeasible_steps.size else None)
        for b, v in r["min_barrier"].items():
            np.testing.assert_allclose(v, tr.barriers[b].min(), rtol=0, atol=0)
        assert r["max_violation"] == max(
            [max(0.0, -v) for v in r["min_barrier"].values()], default=0.0
        )


@pytest.mark.parametrize("name", list(REGISTRY))
def test_experiment_writes_everything(tmp_path, name):
    mod, cfg = _short(name, 120)
    res = mod.run(tmp_path, config=cfg)
    folder = tmp_path / name
    pngs = sorted(p.name for p in folder.glob("*.png"))
    assert len(pngs) == 2, f"{name} must write two figures, wrote {pngs}"
    for r in res.summary["runs"]:
        with np.load(folder / f"{r['name']}.npz") as data:
            for key in ("t", "x", "u", "u_nom", "feasible"):
                assert key in data.files, f"{r['name']}.npz misses array {key}"
            assert data["x"].shape[0] == data["u"].shape[0] + 1
    _check_summary(tmp_path, name, res.summary)
    assert not list(folder.glob(".*.tmp")), "no temporary files are left behind"


def test_run_names_and_flags(tmp_path):
    mod, cfg = _short("adaptive", 30)
    cfg = apply_overrides(cfg, {"u1_mins": [-400.0, -300.0, -200.0]})
    res = mod.run(tmp_path, config=cfg)
    names = [r["name"] for r in res.summary["runs"]]
    assert names == [
        "fixed-400",
        "fixed-300",
        "fixed-200",
        "adaptive-400",
        "adaptive-300",
        "adaptive-200",
    ]
    assert [r["adaptive"] for r in res.summary["runs"]] == [False] * 3 + [True] * 3
    assert [r["u_min"][0] for r in res.summary["runs"]] == [-400.0, -300.0, -200.0] * 2
    tr = dtcbf.Trajectory.load(tmp_path / "adaptive" / "adaptive-400.npz")
    assert "gamma1[h1]" in tr.values and "gamma2[h1]" in tr.extras and "v1[h1]" in tr.extras
    assert np.all((tr.extras["gamma2[h1]"] > 0) & (tr.extras["gamma2[h1]"] < 1))
    res_h = get("hocbf").run(tmp_path, config=_short("hocbf", 20)[1])
    assert [r["name"] for r in res_h.summary["runs"]] == ["hocbf", "unfiltered"]


def test_rerun_gives_same_summary_apart_from_timings(tmp_path):
    mod, cfg = _short("hocbf", 80)
    a = mod.run(tmp_path / "a", config=cfg).summary
    b = mod.run(tmp_path / "b", config=cfg).summary
    for s in (a, b):
        for r in s["runs"]:
            r.pop("solve_time_us")
    assert a == b


def test_hocbf_stays_within_limits_on_a_shortened_run(tmp_path):
    """Not the claim itself (that is measured and reported), but the filter's contract:
    feasible steps keep every joint barrier non-negative."""
    mod, cfg = _short("hocbf", 400)
    res = mod.run(tmp_path, config=cfg)
    tr = dtcbf.Trajectory.load(tmp_path / "hocbf" / "hocbf.npz")
    if tr.feasible.all():
        for b, v in tr.barriers.items():
            assert v.min() >= -1e-9, f"{b} violated although every step was feasible"
    free = res.summary["runs"][1]
    assert free["name"] == "unfiltered" and free["max_violation"] > 0, (
        "the reference violates the limits, so the unfiltered PD must too"
    )


def test_overrides_reject_unknown_and_mistyped_settings():
    cfg = get("adaptive").Config()
    with pytest.raises(ConfigError, match="arm.stepz is not a setting"):
        apply_overrides(cfg, {"arm": {"stepz": 3}})
    with pytest.raises(ConfigError, match="c3 = 'x'; expected a number"):
        apply_overrides(cfg, {"c3": "x"})
    with pytest.raises(ConfigError, match="p1_reading"):
        apply_overrides(cfg, {"p1_reading": "e-8"})
    with pytest.raises(ConfigError, match="arm.steps = -1"):
        apply_overrides(cfg, {"arm": {"steps": -1}})
    with pytest.raises(ConfigError, match="expected KEY=VALUE"):
        parse_assignments(["novalue"])
    assert parse_assignments(["arm.steps=5", "p1_reading=exp(-8)"]) == {
        "arm": {"steps": 5},
        "p1_reading": "exp(-8)",
    }
    new = apply_overrides(cfg, {"arm": {"steps": 5, "a_policy": "reference-ratio"}})
    assert new.arm.steps == 5 and new.arm.a_policy == "reference-ratio" and cfg.arm.steps == 2000
