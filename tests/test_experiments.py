"""The reproduced experiments: outputs, summary schema, determinism, consistency."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

import dtcbf
from dtcbf.errors import ConfigError
from dtcbf.experiments import REGISTRY, get
from dtcbf.experiments.common import ExperimentFailed, apply_overrides, parse_assignments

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
    """Not the claim itself (that is measured and reported), but the filter's contract: while
    every step so far was feasible, every joint barrier stays non-negative (checked for each
    such prefix, whatever happens later), and the run does exercise the constraints."""
    from dtcbf.experiments.hocbf import ACTIVE_TOL

    mod, cfg = _short("hocbf", 400)
    res = mod.run(tmp_path, config=cfg)
    tr = dtcbf.Trajectory.load(tmp_path / "hocbf" / "hocbf.npz")
    # k steps were all feasible <=> k <= first infeasible step (or N if there is none)
    last = int(tr.infeasible_steps[0]) if tr.infeasible_steps.size else tr.steps
    assert last >= 1, "the filter must manage at least one feasible step"
    for b, v in tr.barriers.items():
        assert v.shape == (tr.steps + 1,)
        bad = np.flatnonzero(v[: last + 1] < -1e-9)
        assert bad.size == 0, (
            f"{b}(x_{bad[0]}) = {v[bad[0]]:.3g} < 0 although steps 0..{bad[0] - 1} were feasible"
        )
    active = {name: int((np.abs(row) <= ACTIVE_TOL).sum()) for name, row in tr.constraints.items()}
    assert sum(active.values()) > 0, (
        f"no barrier was ever active ({active}): the check above would be vacuous"
    )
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


# -- configuration checks ---------------------------------------------------------------------
@pytest.mark.parametrize(
    "changes, fragment",
    [
        ({"steps": 0}, "steps = 0; it must be an integer >= 1"),
        ({"steps": -3}, "steps = -3"),
        ({"steps": 2.0}, "steps = 2.0"),
        ({"dt": 0.0}, "dt = 0.0; the sampling time must be > 0"),
        ({"dt": -0.1}, "dt = -0.1"),
        ({"dt": float("nan")}, "dt = nan; it must be a finite number"),
        ({"a11": float("inf")}, "a11 = inf; it must be a finite number"),
        ({"M": "1"}, "M = '1'; it must be a finite number"),
        ({"u_min": 3.0}, "u_min = 3.0 > u_max = 2.0"),
    ],
)
def test_example1_config_is_validated(changes, fragment):
    mod = get("example1")
    with pytest.raises(ConfigError, match=re.escape(fragment)):
        mod.Config(**changes)
    assert mod.Config(steps=1, u_min=2.0, u_max=2.0).steps == 1, "the limits themselves are valid"


def test_example1_config_errors_come_through_overrides():
    mod = get("example1")
    with pytest.raises(ConfigError, match=re.escape("steps = 0; it must be an integer >= 1")):
        apply_overrides(mod.Config(), {"steps": 0})
    for bad in (float("nan"), float("inf"), -float("inf")):  # used to be ValueError/OverflowError
        with pytest.raises(ConfigError, match="steps = .*expected a finite number"):
            apply_overrides(mod.Config(), {"steps": bad})
    with pytest.raises(ConfigError, match="a11 = .*expected a finite number"):
        apply_overrides(mod.Config(), {"a11": 10**400})


@pytest.mark.parametrize(
    "changes, fragment",
    [
        ({"u1_mins": ()}, "u1_mins = []; give at least one"),
        ({"u1_mins": (-400.0, float("nan"))}, "u1_mins[1] = nan"),
        (
            {"u1_mins": (-400.0, 400.0)},
            "u1_mins[1] = 400.0; each u1_min must be a finite number below",
        ),
        ({"u1_mins": (500.0,), "u1_max": 400.0}, "u1_mins[0] = 500.0"),
        ({"u1_max": float("inf")}, "u1_max = inf"),
        ({"u1_mins": (-400.2, -399.9)}, "-400.2, -399.9 give the same run name (fixed-400)"),
        (
            {"u1_mins": (-300.0, -400.0, -300.4)},
            "-300.0, -300.4 give the same run name (fixed-300)",
        ),
    ],
)
def test_adaptive_config_is_validated(changes, fragment):
    with pytest.raises(ConfigError, match=re.escape(fragment)):
        get("adaptive").Config(**changes)


def test_adaptive_duplicate_run_names_are_rejected_through_overrides():
    cfg = get("adaptive").Config()
    with pytest.raises(ConfigError, match="same run name"):
        apply_overrides(cfg, {"u1_mins": [-400.2, -399.9]})
    assert apply_overrides(cfg, {"u1_mins": [-400.0, -390.0]}).u1_mins == (-400.0, -390.0)


@pytest.mark.parametrize(
    "gammas, fragment",
    [
        ({"h4": (0.9, 0.1)}, "gammas.h4 is not a joint-limit barrier; use h1, h2, h3, b1, b2, b3"),
        ({"q1": (0.9, 0.1)}, "gammas.q1 is not a joint-limit barrier"),
        ({"h1": (0.9,)}, "gammas.h1 = (0.9,); give a pair"),
        ({"h1": (0.9, 0.1, 0.1)}, "gammas.h1 = (0.9, 0.1, 0.1); give a pair"),
        ({"h1": 0.9}, "gammas.h1 = 0.9; give a pair"),
        ({"b3": ("a", 0.1)}, "gammas.b3 = ('a', 0.1); give a pair"),
        ([("h1", (0.9, 0.1))], "gammas = [('h1', (0.9, 0.1))]; give an object"),
    ],
)
def test_hocbf_config_is_validated(gammas, fragment):
    with pytest.raises(ConfigError, match=re.escape(fragment)):
        get("hocbf").Config(gammas=gammas)
    assert get("hocbf").Config(gammas={"h3": (0.5, 0.5), "b1": [0.5, 0.5]}).gammas


# -- failures while running -------------------------------------------------------------------
def test_a_failing_run_keeps_its_partial_trajectory(tmp_path):
    """A run that diverges is saved as a partial trajectory with a partial summary.json."""
    mod = get("hocbf")
    cfg = apply_overrides(mod.Config(), {"arm": {"steps": 50, "kp": [1e12, 1e12, 1e12]}})
    with pytest.raises(ExperimentFailed) as info:
        mod.run(tmp_path, config=cfg)
    exc = info.value
    assert exc.run == "unfiltered" and isinstance(exc.error, dtcbf.ValidationError)
    assert exc.__cause__ is exc.error and "non-finite" in str(exc.error)
    folder = tmp_path / "hocbf"
    assert set(exc.files) == {
        folder / "hocbf.npz",
        folder / "unfiltered.npz",
        folder / "summary.json",
    }
    part = dtcbf.Trajectory.load(folder / "unfiltered.npz")
    assert part.partial and 0 < part.steps < 50 and np.isfinite(part.x).all()
    assert part.meta["steps_requested"] == 50
    done = dtcbf.Trajectory.load(folder / "hocbf.npz")
    assert not done.partial and done.steps == 50
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["partial"] is True and summary["claims"] == []
    assert summary["stopped"].startswith("run 'unfiltered' failed: ValidationError:")
    assert "non-finite" in summary["stopped"]
    assert [(r["name"], r["partial"], r["steps"]) for r in summary["runs"]] == [
        ("hocbf", False, 50),
        ("unfiltered", True, part.steps),
    ]
    assert not list(folder.glob(".*.tmp"))


def test_relative_degree_is_checked_before_any_step(tmp_path):
    """A configuration the filter cannot act on is a ValidationError before anything runs,
    not an ExperimentFailed (the CLI reports the first as a configuration error)."""
    mod = get("example1")
    with pytest.raises(dtcbf.RelativeDegreeError) as info:
        mod.run(tmp_path, config=mod.Config(a12=0.0, steps=5))
    assert not isinstance(info.value, ExperimentFailed)
    assert not (tmp_path / "example1").exists() or not list((tmp_path / "example1").iterdir())


# -- claims and figures ------------------------------------------------------------------------
def _trajectory(n: int, constraints: dict, u, u_nom) -> dtcbf.Trajectory:
    return dtcbf.Trajectory(
        t=np.arange(n + 1) * 0.01, x=np.zeros((n + 1, 6)), u=np.asarray(u, float),
        u_nom=np.asarray(u_nom, float), feasible=np.ones(n, bool),
        status=np.full(n, "solved"), policy=np.full(n, "optimal"), solve_time=np.zeros(n),
        diagnosis=np.full(n, ""), constraints=constraints,
    )  # fmt: skip


def test_hocbf_direction_claim_is_not_held_vacuously():
    from dtcbf.experiments.hocbf import _direction_evidence

    n = 4
    never = {"psi2[h1]": np.full(n, 0.3), "psi2[b2]": np.full(n, 0.1)}
    held, evidence = _direction_evidence(_trajectory(n, never, np.zeros((n, 3)), np.ones((n, 3))))
    assert held is False
    assert "h1: never active" in evidence and "b2: never active" in evidence
    assert "not tested" in evidence
    # one active step of h1 with u1 below u_nom1: tested and held
    rows = {"psi2[h1]": np.array([0.3, 0.0, 0.3, 0.3]), "psi2[b2]": np.full(n, 0.1)}
    held, evidence = _direction_evidence(_trajectory(n, rows, np.zeros((n, 3)), np.ones((n, 3))))
    assert held is True and "h1: u1 <= u_nom1 at 1/1 active steps" in evidence
    assert "not tested" not in evidence
    # ... and with u1 above u_nom1 it does not hold
    held, _ = _direction_evidence(_trajectory(n, rows, np.ones((n, 3)), np.zeros((n, 3))))
    assert held is False


def test_fig3_one_colour_per_u1_min(tmp_path, monkeypatch):
    """Fixed and adaptive runs with the same u1_min share a colour (fixed dashed, X at the
    first infeasible step); u_nom is red dashed."""
    import matplotlib.colors as mcolors

    from dtcbf.experiments import adaptive

    mod, cfg = _short("adaptive", 30)
    cfg = apply_overrides(cfg, {"u1_mins": [-400.0, -300.0]})
    mod.run(tmp_path, config=cfg)
    load = lambda n: dtcbf.Trajectory.load(tmp_path / "adaptive" / f"{n}.npz")  # noqa: E731
    fixed = {u: load(f"fixed-{abs(int(u))}") for u in cfg.u1_mins}
    adapt = {u: load(f"adaptive-{abs(int(u))}") for u in cfg.u1_mins}
    fixed[-400.0].feasible[12] = False  # mark a first infeasible step to be drawn
    figures = []
    monkeypatch.setattr(adaptive, "save_figure", lambda fig, path: figures.append(fig) or path)
    adaptive._fig3(cfg, fixed, adapt, tmp_path / "fig3.png")
    (fig,) = figures
    ax_q, ax_u = fig.axes[:2]
    for ax in (ax_q, ax_u):
        lines = {ln.get_label(): ln for ln in ax.get_lines()}
        colours = set()
        for u in cfg.u1_mins:
            f, a = lines[f"fixed, u1_min={u:g}"], lines[f"adaptive, u1_min={u:g}"]
            assert mcolors.same_color(f.get_color(), a.get_color()), u
            assert f.get_linestyle() == "--" and a.get_linestyle() == "-"
            colours.add(mcolors.to_hex(a.get_color()))
        assert len(colours) == len(cfg.u1_mins), "one colour per u1_min"
        marks = [ln for ln in ax.get_lines() if ln.get_marker() == "X"]
        assert len(marks) == 1
        assert mcolors.same_color(marks[0].get_color(), lines["fixed, u1_min=-400"].get_color())
        assert marks[0].get_xdata()[0] == fixed[-400.0].t[12]
        # the fixed run is drawn up to its first infeasible step only
        assert len(lines["fixed, u1_min=-400"].get_xdata()) <= 14
    u_nom = {ln.get_label(): ln for ln in ax_u.get_lines()}["u_nom"]
    assert mcolors.same_color(u_nom.get_color(), "tab:red") and u_nom.get_linestyle() == "--"


def test_a_run_without_a_filter_has_no_infeasible_count_in_the_table():
    from dtcbf.experiments import example1
    from dtcbf.experiments.common import format_table, run_summary

    cfg = example1.Config(steps=20)
    filtered, free = example1.run_specs(cfg)
    rows = []
    for spec in (filtered, free):
        tr = dtcbf.simulate(spec.system, spec.filter, spec.x0, steps=spec.steps, nominal=spec.nominal,
                      barriers=spec.barriers)  # fmt: skip
        rows.append(run_summary(spec.name, tr, u_min=spec.u_min, u_max=spec.u_max, adaptive=False))
    assert [r["filtered"] for r in rows] == [True, False]
    lines = format_table(rows).splitlines()
    assert lines[2].split()[2] == "0" and lines[3].split()[2] == "-"
